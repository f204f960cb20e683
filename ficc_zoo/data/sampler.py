"""Deterministic random windows of frames for pretraining, from one store or a weighted mixture.

A window of ``unroll_steps + frame_stack`` frames whose first observation ends at frame ``i`` is
frames ``i - stack + 1 .. i + T``: the first ``stack`` frames make o_0, each later frame adds one
observation. Before an episode's start the first frame is repeated (as EfficientZero pads its stack at
reset) and a window never runs past an episode's end, so no window mixes two episodes.

``batch(step)`` depends only on ``(seed, step)``: a trainer that stops at step k and restarts with
the same seed sees the very batches it would have seen, with no sampler state to checkpoint.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from ..errors import DataError
from .store import FrameStore

if TYPE_CHECKING:
    from .loader import WindowDataset

#: Fixed seed of the train/val split, so the split does not move when the training seed does.
_SPLIT_SEED = 20230417


@dataclass(frozen=True)
class _Segments:
    """The [start, end) frame ranges of one store that a split samples from, and their window counts."""

    bounds: np.ndarray  # (n, 2) int64
    cum_windows: np.ndarray  # (n,) int64, inclusive cumulative sum of windows per segment

    @property
    def num_windows(self) -> int:
        return int(self.cum_windows[-1]) if len(self.cum_windows) else 0


class WindowSampler:
    """Batches (B, window, C, H, W) uint8 of windows drawn from ``stores`` by ``weights``.

    ``window = unroll_steps + frame_stack``. Every store must hold frames of one shape; the stack is
    ``frame_stack`` (default: the first store's ``obs.frame_stack``). ``split="val"`` holds out whole
    episodes (about ``val_fraction`` of the frames of each store; the tail of a single-episode store),
    so train and val never share a frame.
    """

    def __init__(
        self,
        stores: list[FrameStore],
        window: int,
        *,
        batch_size: int,
        seed: int,
        weights: list[float] | None = None,
        split: Literal["train", "val"] = "train",
        val_fraction: float = 0.05,
        frame_stack: int | None = None,
    ) -> None:
        if not stores:
            raise DataError("no data stores given; pass at least one store or video source")
        stacks = {s.obs.frame_stack for s in stores}
        if frame_stack is None and len(stacks) > 1:
            raise DataError(f"the stores were opened with frame stacks {sorted(stacks)}; pass frame_stack=")
        stack = frame_stack if frame_stack is not None else stores[0].obs.frame_stack
        if stack < 1 or window < stack + 1:
            raise DataError(
                f"window={window} must exceed frame_stack={stack} by at least one (unroll_steps >= 1)"
            )
        if batch_size < 1:
            raise DataError(f"batch_size={batch_size} must be >= 1")
        if split not in ("train", "val"):
            raise DataError(f"split={split!r}; use 'train' or 'val'")
        if not 0.0 <= val_fraction < 1.0:
            raise DataError(f"val_fraction={val_fraction} must be in [0, 1)")
        shapes = {s.frame_shape for s in stores}
        if len(shapes) > 1:
            raise DataError(
                f"the stores hold frames of different shapes {sorted(shapes)}; "
                "ingest them with one model config"
            )
        if weights is None:
            weights = [1.0] * len(stores)
        if len(weights) != len(stores) or any(not w >= 0 for w in weights) or not sum(weights) > 0:
            raise DataError(f"weights {weights} must be {len(stores)} non-negative numbers, not all zero")
        self.stores = list(stores)
        self.window = window
        self.frame_stack = stack
        self.unroll_steps = window - stack
        self.batch_size = batch_size
        self.seed = seed
        self.split = split
        self.val_fraction = val_fraction
        self.frame_shape = stores[0].frame_shape
        self._segments = [self._split(s) for s in self.stores]
        w = np.array(weights, dtype=np.float64)
        # A store with no window in this split cannot be drawn, whatever its weight.
        empty = [k for k, seg in enumerate(self._segments) if seg.num_windows == 0 and w[k] > 0]
        w[empty] = 0.0
        if split == "val" and empty:
            names = ", ".join(str(self.stores[k].path) for k in empty)
            fix = (
                f"use val_fraction > 0 and episodes of at least {2 * (self.unroll_steps + 1)} frames, "
                "or drop split='val'"
            )
            if not w.sum() > 0:
                raise DataError(f"no validation windows in {names}; {fix}")
            warnings.warn(f"no validation windows in {names}; validating on the other stores", stacklevel=2)
        if not w.sum() > 0:
            longest = max((e - s for st in self.stores for s, e in st.episodes), default=0)
            raise DataError(
                f"no episode has the {self.unroll_steps + 1} frames a window of {window} needs "
                f"(longest: {longest}); record longer episodes or lower unroll_steps"
            )
        self.weights = w / w.sum()

    # -- split -----------------------------------------------------------------------------------
    def _split(self, store: FrameStore) -> _Segments:
        min_len = self.unroll_steps + 1
        episodes = [(s, e) for s, e in store.episodes if e - s >= min_len]
        short = len(store.episodes) - len(episodes)
        if short and self.split == "train":
            warnings.warn(
                f"{store.path}: {short} of {len(store.episodes)} episodes are shorter than {min_len} frames "
                "and are never sampled",
                stacklevel=3,
            )
        train, val = _train_val(episodes, self.val_fraction, min_len)
        chosen = train if self.split == "train" else val
        bounds = np.array(chosen, dtype=np.int64).reshape(-1, 2)
        windows = bounds[:, 1] - bounds[:, 0] - self.unroll_steps
        return _Segments(bounds, np.cumsum(windows))

    # -- sampling --------------------------------------------------------------------------------
    @property
    def num_windows(self) -> int:
        """Distinct windows this split can produce, over all stores."""
        return sum(seg.num_windows for seg in self._segments)

    def __len__(self) -> int:
        return self.num_windows

    def window_indices(self, store: int, window: int) -> np.ndarray:
        """Global frame indices (window,) of the ``window``-th window of ``store`` in this split."""
        seg = self._segments[store]
        k = int(np.searchsorted(seg.cum_windows, window, side="right"))
        start = int(seg.bounds[k, 0])
        before = int(seg.cum_windows[k - 1]) if k else 0
        i = start + window - before
        return np.maximum(np.arange(i - self.frame_stack + 1, i + self.unroll_steps + 1), start)

    def sample_indices(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(store ids (B,), frame indices (B, window)) of batch ``step``; a pure function of (seed, step)."""
        rng = np.random.default_rng([self.seed, step, 0x5EED])
        which = rng.choice(len(self.stores), size=self.batch_size, p=self.weights)
        idx = np.empty((self.batch_size, self.window), dtype=np.int64)
        offsets = np.arange(-self.frame_stack + 1, self.unroll_steps + 1)
        for k in np.unique(which):
            rows = np.flatnonzero(which == k)
            seg = self._segments[k]
            w = rng.integers(0, seg.num_windows, size=len(rows))
            ep = np.searchsorted(seg.cum_windows, w, side="right")
            starts = seg.bounds[ep, 0]
            before = np.where(ep > 0, seg.cum_windows[ep - 1], 0)
            ends_obs0 = starts + (w - before)
            idx[rows] = np.maximum(ends_obs0[:, None] + offsets[None, :], starts[:, None])
        return which, idx

    def batch(self, step: int) -> np.ndarray:
        """Batch ``step`` as uint8 (B, window, C, H, W), the layout ``FICCModel.loss`` takes."""
        which, idx = self.sample_indices(step)
        h, w, c = self.frame_shape
        out = np.empty((self.batch_size, self.window, c, h, w), dtype=np.uint8)
        for k in np.unique(which):
            rows = np.flatnonzero(which == k)
            frames = self.stores[k].frames(idx[rows].reshape(-1))
            out[rows] = frames.reshape(len(rows), self.window, h, w, c).transpose(0, 1, 4, 2, 3)
        return out

    def as_dataset(self, start_step: int = 0, num_steps: int | None = None) -> WindowDataset:
        """A map-style torch Dataset of whole batches: item k is ``batch(start_step + k)``.

        Use it with ``DataLoader(ds, batch_size=None, num_workers=N, pin_memory=True)``.
        """
        from .loader import WindowDataset

        return WindowDataset(self, start_step, num_steps if num_steps is not None else 2**62)


def _train_val(
    episodes: list[tuple[int, int]], val_fraction: float, min_len: int
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Hold out whole episodes, chosen by a fixed permutation, for about ``val_fraction`` of the frames."""
    if val_fraction <= 0 or not episodes:
        return episodes, []
    total = sum(e - s for s, e in episodes)
    if len(episodes) == 1:
        s, e = episodes[0]
        n_val = max(min_len, math.ceil(val_fraction * (e - s)))
        if (e - s) - n_val < min_len:
            return episodes, []
        return [(s, e - n_val)], [(e - n_val, e)]
    order = np.random.default_rng(_SPLIT_SEED).permutation(len(episodes))
    val_ids: set[int] = set()
    held = 0
    for k in order:
        if held >= val_fraction * total or len(val_ids) == len(episodes) - 1:
            break
        val_ids.add(int(k))
        held += episodes[k][1] - episodes[k][0]
    train = [ep for k, ep in enumerate(episodes) if k not in val_ids]
    val = [ep for k, ep in enumerate(episodes) if k in val_ids]
    return train, val
