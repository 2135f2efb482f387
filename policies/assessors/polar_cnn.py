"""A small polar-coordinate CNN on the assessor's crops, trained from scratch on CPU.

The second image model of :class:`~policies.assessors.embedded.EmbeddedAssessor` (next to its
hand-made roll-invariant features).  The crop is object-centred and the camera roll about the
optical axis is random, so the network looks at the crop **in polar coordinates about its
centre**: the grayscale crop is sampled on ``radii x angles`` points (bilinear), a roll of the
camera becomes a cyclic shift along the angle axis, every convolution pads that axis
circularly, and a global average pool ends the network.  With ``angles / 4`` divisible by the
network's total down-sampling (``2 ** len(channels)``), a quarter turn of the crop gives
*exactly* the same output (one forward pass, no test-time augmentation); other rolls are
learnt from random angular offsets of the polar grid during training (plus mirror images).

Training (:func:`train_polar_cnn`): binary cross-entropy on soft targets, AdamW with a
one-cycle learning-rate schedule, ``epochs`` passes over the crops, seeded (its own torch
generator; the global torch RNG is left untouched).  No pretrained weights, nothing to download:
~20 s for ~700 crops on two cores with the default sizes; ~3 ms per 12 crops at inference.
Polar sampling was chosen over a Cartesian CNN with quarter-turn test-time augmentation
(measured in ``docs/experiments/ambiguity.md``): the same accuracy at a quarter of the
inference cost, and its invariance is exact rather than averaged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # torch is imported on first use: importing the assessors stays light
    import torch

#: grayscale resolution the crop is reduced to (area average) before the polar sampling
INPUT_RES = 112


@dataclass(frozen=True)
class PolarCNNConfig:
    """Size and training schedule of the polar CNN (defaults: the benchmarked ones).

    Attributes:
        radii / angles: the polar grid (radius 0 .. half the crop width, ``angles`` directions).
        channels: output channels of the conv blocks (3x3 conv, batch norm, ReLU, 2x2 max-pool).
        epochs / batch / lr / weight_decay / dropout: the training schedule (one-cycle to ``lr``).
    """

    radii: int = 32
    angles: int = 64
    channels: tuple[int, ...] = (8, 16, 32, 64)
    epochs: int = 40
    batch: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-3
    dropout: float = 0.3

    def __post_init__(self) -> None:
        if not self.channels or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be positive conv widths, got {self.channels!r}")
        down = 2 ** len(self.channels)
        if self.angles % 4 or (self.angles // 4) % down:
            raise ValueError(f"angles/4 must be a multiple of 2**len(channels) = {down} so that a quarter turn of "
                             f"the crop is an exact shift of the pooled maps; got angles={self.angles}")
        if self.radii < down:
            raise ValueError(f"radii must be >= 2**len(channels) = {down} (one cell left after the pools), "
                             f"got {self.radii}")
        if self.epochs < 1 or self.batch < 1 or self.lr <= 0 or not 0 <= self.dropout < 1:
            raise ValueError("epochs and batch must be >= 1, lr > 0 and 0 <= dropout < 1")


def grayscale(crops: NDArray[np.uint8]) -> "torch.Tensor":
    """(M, H, W, 3) uint8 crops -> (M, 1, INPUT_RES, INPUT_RES) float32 grey in [0, 1]."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(crops)).to(torch.float32).permute(0, 3, 1, 2).mean(1, keepdim=True)
    return F.interpolate(x / 255.0, size=(INPUT_RES, INPUT_RES), mode="area")


def to_polar(gray: "torch.Tensor", radii: int, angles: int, offset: "torch.Tensor | None" = None) -> "torch.Tensor":
    """Bilinear samples of ``gray`` (M, 1, n, n) on the polar grid about the image centre ->
    (M, 1, radii, angles); ``offset`` (M,) rotates each sample's grid (radians; augmentation).
    Angle k is ``2 pi k / angles`` counter-clockwise in the image, radius i ``(i + 0.5) / radii``
    of the half width, so a quarter turn of the image is a shift by ``angles / 4``."""
    import torch
    import torch.nn.functional as F

    M = gray.shape[0]
    r = (torch.arange(radii, dtype=torch.float64) + 0.5) / radii
    a = torch.arange(angles, dtype=torch.float64) * (2 * np.pi / angles)
    a = a[None].expand(M, angles) + (offset.to(torch.float64)[:, None] if offset is not None else 0.0)
    grid = torch.stack([r[None, :, None] * torch.cos(a)[:, None, :], r[None, :, None] * torch.sin(a)[:, None, :]], -1)
    return F.grid_sample(gray, grid.to(gray.dtype), mode="bilinear", padding_mode="border", align_corners=True)


def build_network(config: PolarCNNConfig) -> "torch.nn.Module":
    """The network of ``config`` (untrained): blocks of a 3x3 conv (padded circularly along the
    angle, with zeros along the radius), batch norm, ReLU and a 2x2 max-pool; then a global
    average pool, dropout and one logit."""
    from torch import nn

    layers: list = []
    cin = 1
    for c in config.channels:
        layers += [nn.CircularPad2d((1, 1, 0, 0)), nn.ZeroPad2d((0, 0, 1, 1)), nn.Conv2d(cin, c, 3),
                   nn.BatchNorm2d(c), nn.ReLU(), nn.MaxPool2d(2)]
        cin = c
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(config.dropout), nn.Linear(cin, 1)]
    return nn.Sequential(*layers)


class PolarCNN:
    """A trained polar CNN: :meth:`decision` gives one logit per crop (uncalibrated)."""

    def __init__(self, config: PolarCNNConfig, net: "torch.nn.Module"):
        self.config = config
        self.net = net.eval()

    @classmethod
    def from_arrays(cls, config: PolarCNNConfig, state: dict[str, NDArray]) -> "PolarCNN":
        """Rebuild from :meth:`state_arrays` (``ValueError`` when they do not fit ``config``)."""
        import torch

        net = build_network(config)
        try:
            net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()})
        except RuntimeError as e:
            raise ValueError(f"saved polar-CNN weights do not fit {config}: {e}") from None
        return cls(config, net)

    def decision(self, crops: NDArray[np.uint8]) -> NDArray[np.float64]:
        """(M,) logits for (M, H, W, 3) uint8 crops."""
        if len(crops) == 0:
            return np.zeros(0)
        return self._forward(grayscale(crops))

    def decision_from_gray(self, gray: NDArray[np.float32]) -> NDArray[np.float64]:
        """(M,) logits from the crops' (M, INPUT_RES, INPUT_RES) grayscale in [0, 1] (what
        :func:`grayscale` computes; the hand features compute it too, so the assessor passes theirs)."""
        import torch

        if len(gray) == 0:
            return np.zeros(0)
        return self._forward(torch.from_numpy(np.ascontiguousarray(gray, dtype=np.float32))[:, None])

    def _forward(self, gray: "torch.Tensor") -> NDArray[np.float64]:
        import torch

        with torch.inference_mode():
            x = to_polar(gray, self.config.radii, self.config.angles)
            return self.net(x).squeeze(1).to(torch.float64).numpy()

    def state_arrays(self) -> dict[str, NDArray]:
        """The weights (and batch-norm statistics) as numpy arrays, for saving."""
        return {k: v.detach().cpu().numpy() for k, v in self.net.state_dict().items()}


def train_polar_cnn(crops: NDArray[np.uint8], targets: NDArray, config: PolarCNNConfig = PolarCNNConfig(),
                    seed: int = 0) -> PolarCNN:
    """Train a :class:`PolarCNN` on (N, H, W, 3) uint8 crops and soft targets in [0, 1]."""
    import torch
    import torch.nn.functional as F

    t = torch.as_tensor(np.asarray(targets, dtype=np.float32))
    if len(crops) != len(t) or len(t) == 0:
        raise ValueError(f"need as many targets as crops (and at least one), got {len(crops)} crops, {len(t)} targets")
    gray = grayscale(crops)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        net = build_network(config)
        opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        steps = config.epochs * ((len(t) + config.batch - 1) // config.batch)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, config.lr, total_steps=steps)
        net.train()
        for _ in range(config.epochs):
            perm = torch.randperm(len(t), generator=gen)
            for b in range(0, len(t), config.batch):
                idx = perm[b:b + config.batch]
                if len(idx) < 2:  # batch norm needs two samples
                    continue
                x = to_polar(gray[idx], config.radii, config.angles, torch.rand(len(idx), generator=gen) * 2 * np.pi)
                flip = torch.rand(len(idx), generator=gen) < 0.5
                x = torch.where(flip[:, None, None, None], x.flip(3), x)  # mirror images
                loss = F.binary_cross_entropy_with_logits(net(x).squeeze(1), t[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
    return PolarCNN(config, net)


__all__ = ["INPUT_RES", "PolarCNN", "PolarCNNConfig", "build_network", "grayscale", "to_polar", "train_polar_cnn"]
