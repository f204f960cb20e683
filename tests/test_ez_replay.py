"""Game blocks with padding across block ends, compressed frames, priorities, eviction, persistence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ficc_zoo.ez.replay import EpisodeWriter, FrameCodec, GameBlock, ReplayBuffer

STACK = 3
CODEC = FrameCodec((1, 4, 4), "uint8", 1)


def _frame(i: int) -> np.ndarray:
    return np.full((1, 4, 4), i % 251, dtype=np.uint8)


def _stack(i: int) -> np.ndarray:
    """The observation a frame-stacking env gives at step i: frames i-2, i-1, i."""
    return np.concatenate([_frame(max(j, 0)) for j in range(i - STACK + 1, i + 1)])


def _episode(writer: EpisodeWriter, length: int, terminated: bool = True, start: int = 0) -> list[GameBlock]:
    writer.reset(_stack(start))
    blocks: list[GameBlock] = []
    for t in range(start, start + length):
        last = t == start + length - 1
        policy = np.array([0.25, 0.75], dtype=np.float32)
        blocks += writer.step(
            t % 2, float(t), 10.0 + t, policy, _stack(t + 1), terminated and last, not terminated and last
        )
    return blocks


def test_blocks_are_padded_with_the_next_block_start() -> None:
    writer = EpisodeWriter(CODEC, STACK, block_size=4, pad=3)
    blocks = _episode(writer, 10)
    assert [(b.sample_len, b.num_steps, b.terminal) for b in blocks] == [
        (4, 7, False),
        (4, 6, True),
        (2, 2, True),
    ]
    buf = ReplayBuffer(CODEC, STACK, capacity=100, alpha=0.6)
    for b in blocks:
        buf.push(b)
    assert len(buf) == 10
    # Every observation (including padding) reconstructs the env's stack exactly.
    starts = [0, 4, 8]
    for bi, (block, s) in enumerate(zip(blocks, starts)):
        pos = np.arange(block.num_steps + 1)
        obs = buf.observations(np.full(len(pos), bi), pos)
        assert np.array_equal(obs, np.stack([_stack(s + p) for p in pos]))
        assert block.rewards.tolist() == [float(s + p) for p in range(block.num_steps)]


def test_truncated_episode_is_not_terminal() -> None:
    writer = EpisodeWriter(CODEC, STACK, block_size=50, pad=3)
    (block,) = _episode(writer, 5, terminated=False)
    assert not block.terminal and block.num_steps == 5


def test_frames_are_compressed() -> None:
    codec = FrameCodec((3, 96, 96), "uint8", 1)
    frame = np.zeros((3, 96, 96), dtype=np.uint8)
    frame[:, 40:50] = 200
    data = codec.encode(frame)
    assert len(data) < frame.nbytes // 20
    assert np.array_equal(codec.decode(data), frame)


def _buffer_with(lengths: list[int], capacity: int = 1000) -> ReplayBuffer:
    buf = ReplayBuffer(CODEC, STACK, capacity=capacity, alpha=0.6)
    writer = EpisodeWriter(CODEC, STACK, block_size=1000, pad=3)
    for n in lengths:
        for b in _episode(writer, n):
            buf.push(b)
    return buf


def test_new_data_gets_max_priority_and_sampling_is_proportional() -> None:
    buf = _buffer_with([4])
    assert buf.priorities.tolist() == [1.0] * 4
    buf.update_priorities(np.array([0, 1, 2, 3]), np.array([1.0, 2.0, 4.0, 8.0]))
    writer = EpisodeWriter(CODEC, STACK, block_size=1000, pad=3)
    for b in _episode(writer, 2):
        buf.push(b)
    assert buf.priorities.tolist() == [1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
    rng = np.random.default_rng(0)
    sample = buf.sample(60000, beta=0.4, rng=rng)
    p = buf.priorities**0.6
    probs = p / p.sum()
    freq = np.bincount(sample.ids, minlength=6) / 60000
    assert np.allclose(freq, probs, atol=0.01)
    # Importance weights: (N P(i))^-beta normalised by the batch maximum.
    w = (6 * probs[sample.ids]) ** -0.4
    assert np.allclose(sample.weights, w / w.max(), rtol=1e-5)


def test_capacity_evicts_oldest_blocks_and_ignores_stale_updates() -> None:
    buf = _buffer_with([5, 5, 5], capacity=10)
    assert len(buf) == 10 and buf.first_id == 5 and buf.next_id == 15
    blocks, pos = buf.locate(np.array([5, 9, 10, 14]))
    assert blocks.tolist() == [0, 0, 1, 1] and pos.tolist() == [0, 4, 0, 4]
    before = buf.priorities
    buf.update_priorities(np.array([2, 12]), np.array([7.0, 3.0]))  # id 2 was evicted
    after = buf.priorities
    assert after[12 - 5] == 3.0
    assert np.array_equal(np.delete(after, 7), np.delete(before, 7))


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    buf = _buffer_with([7, 3, 9])
    buf.update_priorities(np.arange(19), np.linspace(0.1, 2.0, 19))
    path = tmp_path / "replay.npz"
    buf.save(path)
    other = ReplayBuffer(CODEC, STACK, capacity=1000, alpha=0.6)
    other.load(path)
    assert other.first_id == buf.first_id and len(other) == len(buf)
    assert np.array_equal(other.priorities, buf.priorities)
    for a, b in zip(buf.blocks, other.blocks):
        assert a.frames == b.frames and a.terminal == b.terminal and a.sample_len == b.sample_len
        for name in ("actions", "rewards", "root_values", "policies"):
            assert np.array_equal(getattr(a, name), getattr(b, name))
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    assert np.array_equal(buf.sample(16, 0.5, r1).ids, other.sample(16, 0.5, r2).ids)


def test_load_refuses_a_damaged_file(tmp_path: Path) -> None:
    from ficc_zoo.errors import CheckpointError

    path = tmp_path / "replay.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(CheckpointError):
        ReplayBuffer(CODEC, STACK, capacity=10, alpha=0.6).load(path)
