"""Prioritised replay of game blocks with compressed frames and a bounded number of transitions.

An episode is cut into blocks of ``block_size`` steps. A block that ends before its episode does is
padded with the first ``unroll_steps + td_steps`` steps of the next block, so n-step targets read across
the cut; it enters the buffer once that padding exists. Each frame is stored once, zlib-compressed, and
an observation is the stack of ``frame_stack`` consecutive frames (frame-stacking envs shift the stack by
one frame per step, which is what makes this lossless).

Priorities follow prioritised experience replay: P(i) = p_i^alpha / sum_j p_j^alpha, new transitions get
the current maximum priority, importance weights (N P(i))^-beta are normalised by the batch maximum, and
priority updates for transitions already evicted are ignored. Transition ids are global and increase
with insertion, so an id also tells a transition's age (for the adaptive TD horizon).
"""

from __future__ import annotations

import io
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CheckpointError
from ..io import atomic_write_bytes


@dataclass(frozen=True)
class FrameCodec:
    """How one stored frame is encoded: shape, dtype and zlib level (0: raw bytes)."""

    shape: tuple[int, ...]
    dtype: str
    level: int

    def encode(self, frame: np.ndarray) -> bytes:
        raw = np.ascontiguousarray(frame, dtype=self.dtype).tobytes()
        return zlib.compress(raw, self.level) if self.level > 0 else raw

    def decode(self, data: bytes) -> np.ndarray:
        raw = zlib.decompress(data) if self.level > 0 else data
        return np.frombuffer(raw, dtype=self.dtype).reshape(self.shape)


@dataclass
class GameBlock:
    """Steps 0..n-1 of an episode segment and observations 0..n (``frames`` holds n + stack frames).

    Positions ``0..sample_len-1`` are sampled; the rest is padding from the next block. ``terminal``
    says whether observation n ends the episode (value 0) or is bootstrapped (block cut, time limit).
    """

    frames: list[bytes]
    actions: np.ndarray
    rewards: np.ndarray
    root_values: np.ndarray
    policies: np.ndarray
    sample_len: int
    terminal: bool

    @property
    def num_steps(self) -> int:
        return len(self.actions)


class _OpenBlock:
    def __init__(self, frames: list[bytes]):
        self.frames = frames
        self.actions: list[int] = []
        self.rewards: list[float] = []
        self.root_values: list[float] = []
        self.policies: list[np.ndarray] = []
        self.sample_len = 0

    def append(self, frame: bytes, action: int, reward: float, root_value: float, policy: np.ndarray) -> None:
        self.frames.append(frame)
        self.actions.append(action)
        self.rewards.append(reward)
        self.root_values.append(root_value)
        self.policies.append(policy)

    def finish(self, terminal: bool, sample_len: int | None = None) -> GameBlock:
        return GameBlock(
            frames=self.frames,
            actions=np.asarray(self.actions, dtype=np.int64),
            rewards=np.asarray(self.rewards, dtype=np.float32),
            root_values=np.asarray(self.root_values, dtype=np.float32),
            policies=np.stack(self.policies).astype(np.float32),
            sample_len=sample_len if sample_len is not None else len(self.actions),
            terminal=terminal,
        )


class EpisodeWriter:
    """Cuts one env's stream of transitions into padded :class:`GameBlock` s."""

    def __init__(self, codec: FrameCodec, stack: int, block_size: int, pad: int):
        self.codec = codec
        self.stack = stack
        self.block_size = block_size
        self.pad = pad
        self.current: _OpenBlock | None = None
        self.pending: _OpenBlock | None = None

    def _split(self, obs: np.ndarray) -> list[bytes]:
        if self.stack == 1:
            return [self.codec.encode(obs)]
        frames = np.asarray(obs).reshape(self.stack, *self.codec.shape)
        return [self.codec.encode(f) for f in frames]

    def _last_frame(self, obs: np.ndarray) -> bytes:
        if self.stack == 1:
            return self.codec.encode(obs)
        return self.codec.encode(np.asarray(obs).reshape(self.stack, *self.codec.shape)[-1])

    def reset(self, obs: np.ndarray) -> None:
        """Start a new episode at observation ``obs`` (whatever was open is dropped)."""
        self.current = _OpenBlock(self._split(obs))
        self.pending = None

    def step(
        self,
        action: int,
        reward: float,
        root_value: float,
        policy: np.ndarray,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> list[GameBlock]:
        """Record one transition; returns the blocks it completed (padded ones first)."""
        if self.current is None:
            raise RuntimeError("EpisodeWriter.step before reset")
        frame = self._last_frame(next_obs)
        done: list[GameBlock] = []
        if self.pending is not None:
            self.pending.append(frame, action, reward, root_value, policy)
        self.current.append(frame, action, reward, root_value, policy)
        if self.pending is not None and (
            len(self.pending.actions) - self.pending.sample_len >= self.pad or terminated or truncated
        ):
            # If the episode ends now, the padding reaches its last observation.
            done.append(self.pending.finish(terminal=terminated, sample_len=self.pending.sample_len))
            self.pending = None
        if terminated or truncated:
            done.append(self.current.finish(terminal=terminated))
            self.current = None
        elif len(self.current.actions) >= self.block_size:
            self.current.sample_len = self.block_size
            self.pending = self.current
            self.current = _OpenBlock(self._split(next_obs))
        return done


def stack_observations(
    blocks: list[GameBlock], codec: FrameCodec, stack: int, block_idx: np.ndarray, positions: np.ndarray
) -> np.ndarray:
    """Decode and stack the observations at (block, position) pairs, each frame decoded once."""
    cache: dict[tuple[int, int], np.ndarray] = {}
    out = []
    for b, t in zip(np.asarray(block_idx).tolist(), np.asarray(positions).tolist()):
        block = blocks[b]
        frames = []
        for j in range(t, t + stack):
            key = (b, j)
            if key not in cache:
                cache[key] = codec.decode(block.frames[j])
            frames.append(cache[key])
        out.append(frames[0] if stack == 1 else np.concatenate(frames, axis=0))
    return np.stack(out)


@dataclass
class ReplayView:
    """Some blocks of a buffer plus its ``next_id``: everything target computation reads."""

    blocks: list[GameBlock]
    codec: FrameCodec
    stack: int
    next_id: int

    def observations(self, blocks: np.ndarray, positions: np.ndarray) -> np.ndarray:
        return stack_observations(self.blocks, self.codec, self.stack, blocks, positions)


@dataclass
class Sample:
    """Indices of a sampled batch: block index, position in block, global id, importance weight."""

    blocks: np.ndarray
    positions: np.ndarray
    ids: np.ndarray
    weights: np.ndarray


class ReplayBuffer:
    """Blocks in insertion order, one flat priority array over their sampleable positions."""

    def __init__(self, codec: FrameCodec, stack: int, capacity: int, alpha: float, eps: float = 1e-6):
        self.codec = codec
        self.stack = stack
        self.capacity = capacity
        self.alpha = alpha
        self.eps = eps
        self.blocks: list[GameBlock] = []
        self._starts = np.zeros(0, dtype=np.int64)  # flat offset of each block
        self._priorities = np.zeros(0, dtype=np.float64)
        #: Global id of the first sampleable transition still stored.
        self.first_id = 0

    # -- contents ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._priorities.size)

    @property
    def next_id(self) -> int:
        """Transitions ever added (the id the next one gets)."""
        return self.first_id + len(self)

    def push(self, block: GameBlock) -> None:
        if block.sample_len < 1:
            return
        prio = float(self._priorities.max()) if len(self) else 1.0
        self._starts = np.append(self._starts, len(self))
        self.blocks.append(block)
        self._priorities = np.concatenate([self._priorities, np.full(block.sample_len, prio)])
        # Evict whole blocks, oldest first, while the rest still holds `capacity` transitions.
        while len(self.blocks) > 1 and len(self) - self.blocks[0].sample_len >= self.capacity:
            n = self.blocks.pop(0).sample_len
            self._priorities = self._priorities[n:]
            self._starts = self._starts[1:] - n
            self.first_id += n

    def locate(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(block index, position) of stored global ids."""
        flat = np.asarray(ids, dtype=np.int64) - self.first_id
        blocks = np.searchsorted(self._starts, flat, side="right") - 1
        return blocks, flat - self._starts[blocks]

    # -- prioritised sampling ----------------------------------------------------------------------
    def sample(self, batch_size: int, beta: float, rng: np.random.Generator) -> Sample:
        if not len(self):
            raise RuntimeError("cannot sample from an empty replay buffer")
        p = self._priorities**self.alpha
        probs = p / p.sum()
        flat = rng.choice(len(self), size=batch_size, p=probs)
        weights = (len(self) * probs[flat]) ** (-beta)
        weights = weights / weights.max()
        ids = flat + self.first_id
        blocks, positions = self.locate(ids)
        return Sample(blocks, positions, ids, weights.astype(np.float32))

    def update_priorities(self, ids: np.ndarray, priorities: np.ndarray) -> None:
        """Write new priorities back; ids evicted since they were sampled are ignored."""
        ids = np.asarray(ids, dtype=np.int64)
        keep = ids >= self.first_id
        self._priorities[ids[keep] - self.first_id] = np.asarray(priorities, dtype=np.float64)[keep] + 0.0

    @property
    def priorities(self) -> np.ndarray:
        return self._priorities.copy()

    # -- observations -----------------------------------------------------------------------------
    def observations(self, blocks: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Stacked observations at (block, position) pairs: (N, C*stack, H, W) or (N, D)."""
        return stack_observations(self.blocks, self.codec, self.stack, blocks, positions)

    def view(self, sample: Sample) -> tuple[ReplayView, Sample]:
        """The blocks ``sample`` reads, detached from the buffer, and the sample re-indexed into them.

        What a reanalysis worker in another process needs to compute targets: a few blocks instead of
        the whole buffer. Global ids (and so transition ages) are unchanged.
        """
        used, local = np.unique(sample.blocks, return_inverse=True)
        view = ReplayView([self.blocks[int(b)] for b in used], self.codec, self.stack, self.next_id)
        return view, Sample(local.astype(np.int64), sample.positions, sample.ids, sample.weights)

    # -- persistence (no pickle: .npz of plain arrays, read with allow_pickle=False) ----------------
    def save(self, path: str | Path) -> None:
        frame_lens = [len(f) for b in self.blocks for f in b.frames]
        arrays: dict[str, Any] = {
            "meta": np.array([self.first_id, len(self.blocks)], dtype=np.int64),
            "priorities": self._priorities,
            "num_steps": np.array([b.num_steps for b in self.blocks], dtype=np.int64),
            "sample_len": np.array([b.sample_len for b in self.blocks], dtype=np.int64),
            "terminal": np.array([b.terminal for b in self.blocks], dtype=bool),
            "frame_lens": np.array(frame_lens, dtype=np.int64),
            "frames": np.frombuffer(b"".join(f for b in self.blocks for f in b.frames), dtype=np.uint8),
        }
        for name in ("actions", "rewards", "root_values", "policies"):
            parts = [getattr(b, name) for b in self.blocks]
            arrays[name] = np.concatenate(parts) if parts else np.zeros(0)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())

    def load(self, path: str | Path) -> None:
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError) as e:
            raise CheckpointError(
                f"{path} is not a readable replay file ({e}); the checkpoint is damaged"
            ) from None
        first_id, n_blocks = (int(v) for v in arrays["meta"])
        blob = arrays["frames"].tobytes()
        frame_ends = np.cumsum(arrays["frame_lens"])
        frame_starts = frame_ends - arrays["frame_lens"]
        self.blocks = []
        fi = si = 0
        for i in range(n_blocks):
            n = int(arrays["num_steps"][i])
            nf = n + self.stack
            frames = [blob[frame_starts[j] : frame_ends[j]] for j in range(fi, fi + nf)]
            fi += nf
            self.blocks.append(
                GameBlock(
                    frames=frames,
                    actions=arrays["actions"][si : si + n].astype(np.int64),
                    rewards=arrays["rewards"][si : si + n].astype(np.float32),
                    root_values=arrays["root_values"][si : si + n].astype(np.float32),
                    policies=arrays["policies"][si : si + n].astype(np.float32),
                    sample_len=int(arrays["sample_len"][i]),
                    terminal=bool(arrays["terminal"][i]),
                )
            )
            si += n
        self.first_id = first_id
        self._priorities = arrays["priorities"].astype(np.float64)
        lens = np.array([b.sample_len for b in self.blocks], dtype=np.int64)
        self._starts = (
            np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
            if n_blocks
            else np.zeros(0, np.int64)
        )


__all__ = [
    "EpisodeWriter",
    "FrameCodec",
    "GameBlock",
    "ReplayBuffer",
    "ReplayView",
    "Sample",
    "stack_observations",
]
