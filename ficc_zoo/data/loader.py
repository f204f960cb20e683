"""A torch ``Dataset`` view of a :class:`WindowSampler`, for ``DataLoader`` workers and pinned memory.

Each item is a whole batch, so the loader is used with ``batch_size=None``; because a batch is a pure
function of (seed, step), workers need no shared state and item k is the same in every process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch.utils.data import Dataset

if TYPE_CHECKING:
    from .sampler import WindowSampler


class WindowDataset(Dataset[torch.Tensor]):
    """Item ``k`` is ``torch.from_numpy(sampler.batch(start_step + k))`` (uint8, B x window x C x H x W)."""

    def __init__(self, sampler: WindowSampler, start_step: int, num_steps: int) -> None:
        self.sampler = sampler
        self.start_step = start_step
        self.num_steps = num_steps

    def __len__(self) -> int:
        return self.num_steps

    def __getitem__(self, k: int) -> torch.Tensor:
        if not 0 <= k < self.num_steps:
            raise IndexError(k)
        return torch.from_numpy(self.sampler.batch(self.start_step + k))
