"""Sampler windows are frame-exact against the source, stack at episode starts, never cross episodes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from ficc_zoo.config import ObsConfig
from ficc_zoo.data import FrameStore, WindowSampler, ingest
from ficc_zoo.errors import DataError

OBS = ObsConfig(height=16, width=16, grayscale=True, frame_stack=3)
STACK, T = 3, 4
WINDOW = STACK + T


def _indexed_frames(n: int, offset: int = 0) -> np.ndarray:
    """Gray 16x16 frames whose pixels spell their own index, so a sampled frame says where it came from."""
    idx = np.arange(offset, offset + n)
    frames = np.zeros((n, 16, 16), np.uint8)
    frames[:, :8] = (idx % 256)[:, None, None]
    frames[:, 8:] = (idx // 256)[:, None, None]
    return frames


def _decode(window: np.ndarray) -> np.ndarray:
    """(window, 1, 16, 16) -> source frame indices."""
    return window[:, 0, 0, 0].astype(np.int64) + 256 * window[:, 0, 15, 0].astype(np.int64)


def _store(tmp_path: Path, name: str, lengths: list[int], offset: int = 0) -> tuple[FrameStore, np.ndarray]:
    frames = _indexed_frames(sum(lengths), offset)
    terminals = np.zeros(len(frames), bool)
    terminals[np.cumsum(lengths) - 1] = True
    np.savez(tmp_path / f"{name}.npz", frames=frames, terminals=terminals)
    return ingest(tmp_path / f"{name}.npz", tmp_path / name, OBS), frames


def test_windows_are_frame_exact_stacked_at_start_and_within_episodes(tmp_path: Path) -> None:
    lengths = [5, 30, 8, 12]  # the first has exactly T + 1 frames: one window
    store, source = _store(tmp_path, "a", lengths)
    sampler = WindowSampler([store], WINDOW, batch_size=64, seed=3, val_fraction=0.0)
    assert len(sampler) == sampler.num_windows == sum(n - T for n in lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    padded = 0
    for step in range(20):
        batch = sampler.batch(step)
        assert batch.shape == (64, WINDOW, 1, 16, 16) and batch.dtype == np.uint8
        for window in batch:
            idx = _decode(window)
            # Frame-exact against the source array (not the store).
            np.testing.assert_array_equal(window[:, 0], source[idx])
            i = idx[STACK - 1]  # last frame of o_0
            ep = int(np.searchsorted(starts, i, side="right") - 1)
            s, e = starts[ep], starts[ep] + lengths[ep]
            assert i + T <= e - 1, "window runs past the episode end"
            np.testing.assert_array_equal(idx[STACK - 1 :], np.arange(i, i + T + 1))
            np.testing.assert_array_equal(idx[:STACK], np.maximum(np.arange(i - STACK + 1, i + 1), s))
            padded += int(idx[0] == idx[1] == s)
    assert padded > 0, "no window started at an episode start"
    # Every window index maps to the same frames through the public index helper.
    np.testing.assert_array_equal(sampler.window_indices(0, 0), [0, 0, 0, 1, 2, 3, 4])
    np.testing.assert_array_equal(
        sampler.window_indices(0, sampler.num_windows - 1), np.arange(55 - WINDOW, 55)
    )


def test_batches_are_a_pure_function_of_seed_and_step(tmp_path: Path) -> None:
    store, _ = _store(tmp_path, "a", [40, 40])
    a = WindowSampler([store], WINDOW, batch_size=16, seed=7)
    b = WindowSampler([FrameStore.open(store.path)], WINDOW, batch_size=16, seed=7)
    np.testing.assert_array_equal(a.batch(123), b.batch(123))
    np.testing.assert_array_equal(a.batch(5), a.batch(5))
    assert not np.array_equal(a.batch(5), a.batch(6))
    assert not np.array_equal(a.batch(5), WindowSampler([store], WINDOW, batch_size=16, seed=8).batch(5))


def test_mixture_samples_each_store_by_weight_not_by_size(tmp_path: Path) -> None:
    big, _ = _store(tmp_path, "big", [400, 400], offset=0)
    small, _ = _store(tmp_path, "small", [40], offset=1000)
    fair = WindowSampler([big, small], WINDOW, batch_size=64, seed=0, val_fraction=0.0)
    which = np.concatenate([fair.sample_indices(s)[0] for s in range(40)])
    assert 0.45 < (which == 1).mean() < 0.55
    batch = fair.batch(0)
    from_small = _decode(batch[fair.sample_indices(0)[0] == 1][0])
    assert (from_small >= 1000).all()
    skewed = WindowSampler([big, small], WINDOW, batch_size=64, seed=0, weights=[3, 1], val_fraction=0.0)
    which = np.concatenate([skewed.sample_indices(s)[0] for s in range(40)])
    assert 0.70 < (which == 0).mean() < 0.80


def test_val_split_holds_out_whole_episodes_or_the_tail(tmp_path: Path) -> None:
    store, _ = _store(tmp_path, "multi", [20] * 10)
    seen = {}
    for split in ("train", "val"):
        sampler = WindowSampler([store], WINDOW, batch_size=64, seed=1, split=split, val_fraction=0.2)
        seen[split] = {int(i) for step in range(10) for w in sampler.batch(step) for i in _decode(w)}
    assert seen["val"] and seen["train"] and not seen["train"] & seen["val"]
    val_episodes = {i // 20 for i in seen["val"]}
    assert len(val_episodes) == 2 and all(i // 20 not in val_episodes for i in seen["train"])

    single, _ = _store(tmp_path, "single", [100])
    val = WindowSampler([single], WINDOW, batch_size=32, seed=0, split="val", val_fraction=0.1)
    train = WindowSampler([single], WINDOW, batch_size=32, seed=0, split="train", val_fraction=0.1)
    val_idx = {int(i) for s in range(5) for w in val.batch(s) for i in _decode(w)}
    train_idx = {int(i) for s in range(5) for w in train.batch(s) for i in _decode(w)}
    assert min(val_idx) >= 90 and max(train_idx) < 90


def test_short_episodes_and_bad_arguments(tmp_path: Path) -> None:
    store, _ = _store(tmp_path, "a", [3, 20])
    with pytest.warns(UserWarning, match="1 of 2 episodes are shorter"):
        sampler = WindowSampler([store], WINDOW, batch_size=8, seed=0, val_fraction=0.0)
    assert sampler.num_windows == 20 - T
    tiny, _ = _store(tmp_path, "tiny", [3, 4])
    with pytest.raises(DataError, match="longest: 4"), pytest.warns(UserWarning):
        WindowSampler([tiny], WINDOW, batch_size=8, seed=0)
    with pytest.raises(DataError, match="no validation windows"):
        WindowSampler([store], WINDOW, batch_size=8, seed=0, split="val", val_fraction=0.0)
    # A store too small to hold out anything is left out of validation, not the whole split.
    short, _ = _store(tmp_path, "short", [8])
    two, _ = _store(tmp_path, "two", [20, 20])
    with pytest.warns(UserWarning, match="validating on the other stores"):
        val = WindowSampler([short, two], WINDOW, batch_size=8, seed=0, split="val", val_fraction=0.2)
    assert val.weights.tolist() == [0.0, 1.0]
    with pytest.raises(DataError, match="must exceed frame_stack"):
        WindowSampler([store], STACK, batch_size=8, seed=0)
    np.save(tmp_path / "rgb.npy", np.zeros((10, 16, 16, 3), np.uint8))
    rgb = ingest(tmp_path / "rgb.npy", tmp_path / "rgb", ObsConfig(16, 16, False, 3))
    with pytest.raises(DataError, match="different shapes"):
        WindowSampler([store, rgb], WINDOW, batch_size=8, seed=0)


def test_torch_dataset_view_with_dataloader_workers(tmp_path: Path) -> None:
    store, _ = _store(tmp_path, "a", [30, 30])
    sampler = WindowSampler([store], WINDOW, batch_size=8, seed=2)
    ds = sampler.as_dataset(start_step=10, num_steps=4)
    assert len(ds) == 4
    for workers in (0, 2):
        loader = DataLoader(ds, batch_size=None, num_workers=workers, pin_memory=False)
        got = list(loader)
        assert len(got) == 4
        for k, item in enumerate(got):
            assert item.dtype == torch.uint8
            np.testing.assert_array_equal(item.numpy(), sampler.batch(10 + k))
