"""Observation augmentation for pretraining: random shift + intensity, as in EfficientZero and FICC.

Each observation (a frame stack) gets its own integer shift of up to ``pad`` pixels, equivalent to a
replicate pad followed by a random crop back to the original size, and its own brightness factor
``1 + scale * clip(N(0, 1), -2, 2)``. The model applies this only to encoder inputs, so decoder
targets stay clean and no frame is augmented that nothing reads.

Randomness comes from an explicit :class:`torch.Generator` (CPU) so that a training step's
augmentation depends only on its seed: that is what makes ``ficc pretrain --resume`` exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class AugmentConfig:
    """Shift (replicate pad + random crop) and intensity augmentation; 0 disables a part."""

    #: Maximum shift in pixels (EfficientZero / FICC: replicate pad 4, then crop).
    pad: int = 4
    #: Std of the multiplicative intensity noise (EfficientZero / FICC: 0.05, clipped at 2 sigma).
    intensity: float = 0.05
    #: Draw one shift and intensity per window instead of per observation (the paper's and released
    #: code's choice). Independent shifts of s_t and s_{t+1} move the whole frame by up to 2 * pad
    #: pixels, drowning the few-pixel motion the LAG must read; a short run then learns a LAG that
    #: only sees augmentation, and collapses onto one code on clean data.
    per_window: bool = False

    @property
    def enabled(self) -> bool:
        return self.pad > 0 or self.intensity > 0


def shift(x: Tensor, dy: Tensor, dx: Tensor) -> Tensor:
    """Shift each image of ``x`` (N, C, H, W) by (dy[n], dx[n]) pixels, replicating the border.

    Identical to ``F.pad(x, (p,) * 4, mode="replicate")`` followed by a crop at offset (p + dy, p + dx),
    but done as two gathers with clamped indices: no padded copy of the batch is materialised.
    """
    n, c, h, w = x.shape
    rows = (torch.arange(h, device=x.device)[None, :] + dy[:, None]).clamp_(0, h - 1)  # (N, H)
    cols = (torch.arange(w, device=x.device)[None, :] + dx[:, None]).clamp_(0, w - 1)  # (N, W)
    x = torch.gather(x, 2, rows[:, None, :, None].expand(n, c, h, w))
    return torch.gather(x, 3, cols[:, None, None, :].expand(n, c, h, w))


class Augmenter:
    """Callable ``(N, C, H, W) float -> (N, C, H, W)`` drawing fresh shifts and intensities per image.

    ``seed`` fixes the whole stream; :meth:`reseed` restarts it (the trainer reseeds at every step from
    (run seed, step, rank)). Random numbers are drawn on the CPU and moved, so a run draws the same
    augmentation on CPU and CUDA.
    """

    def __init__(self, config: AugmentConfig | None = None, seed: int = 0):
        self.config = config or AugmentConfig()
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(seed)

    def reseed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def __call__(self, x: Tensor, window: int = 1) -> Tensor:
        """Augment images ``x`` (N, C, H, W); each run of ``window`` consecutive images is one window."""
        cfg = self.config
        n = x.shape[0]
        group = window if cfg.per_window else 1
        if n % group:
            raise ValueError(f"{n} images do not split into windows of {group}")
        draws = n // group
        if cfg.pad > 0:
            offsets = torch.randint(-cfg.pad, cfg.pad + 1, (2, draws), generator=self.generator)
            offsets = offsets.repeat_interleave(group, dim=1).to(x.device, non_blocking=True)
            x = shift(x, offsets[0], offsets[1])
        if cfg.intensity > 0:
            noise = torch.randn((draws, 1, 1, 1), generator=self.generator).clamp_(-2.0, 2.0)
            noise = noise.repeat_interleave(group, dim=0)
            x = x * (1.0 + cfg.intensity * noise).to(device=x.device, dtype=x.dtype)
        return x


__all__ = ["AugmentConfig", "Augmenter", "shift"]
