"""A synthetic action-free video game with known hidden actions, for tests and sanity checks.

A bright square (the agent) moves by a hidden action (noop, left, right, up, down) each step, and a dim
square (the distractor) bounces on its own. A model trained on the frames alone should give latent codes
that recover the hidden actions; the distractor punishes a LAG that encodes the next frame instead of
the change the agent caused (the shortcut of section 4.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Agent displacement (dy, dx) per hidden action.
MOVES: tuple[tuple[int, int], ...] = ((0, 0), (0, -1), (0, 1), (-1, 0), (1, 0))


@dataclass(frozen=True)
class SpriteGame:
    """Frames are (size, size, 1) uint8; the agent moves ``step`` pixels per action."""

    size: int = 64
    agent: int = 8
    distractor: int = 6
    step: int = 4

    @property
    def num_actions(self) -> int:
        return len(MOVES)

    def episode(self, length: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One episode: ``length`` frames and the ``length - 1`` hidden actions between them."""
        lo, hi = self.step, self.size - self.agent - self.step
        pos = rng.integers(lo, hi + 1, size=2)
        d_pos = rng.uniform(0, self.size - self.distractor, size=2)
        d_vel = rng.choice([-4.0, -3.0, 3.0, 4.0], size=2) * self.size / 64
        frames = np.zeros((length, self.size, self.size, 1), dtype=np.uint8)
        actions = rng.integers(0, self.num_actions, size=length - 1)
        for t in range(length):
            frame = frames[t, :, :, 0]
            dy, dx = int(d_pos[0]), int(d_pos[1])
            frame[dy : dy + self.distractor, dx : dx + self.distractor] = 160
            frame[pos[0] : pos[0] + self.agent, pos[1] : pos[1] + self.agent] = 255
            if t == length - 1:
                break
            move = np.array(MOVES[actions[t]]) * self.step
            # Actions that would leave the board are re-drawn, so every recorded action has an effect.
            while not (lo <= pos[0] + move[0] <= hi and lo <= pos[1] + move[1] <= hi):
                actions[t] = rng.integers(0, self.num_actions)
                move = np.array(MOVES[actions[t]]) * self.step
            pos = pos + move
            d_pos = d_pos + d_vel
            for i in range(2):
                if not 0 <= d_pos[i] <= self.size - self.distractor:
                    d_vel[i] = -d_vel[i]
                    d_pos[i] = np.clip(d_pos[i], 0, self.size - self.distractor)
        return frames, actions

    def dataset(self, episodes: int, length: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        rng = np.random.default_rng(seed)
        pairs = [self.episode(length, rng) for _ in range(episodes)]
        return [f for f, _ in pairs], [a for _, a in pairs]


def windows(
    frames: list[np.ndarray], actions: list[np.ndarray], window: int, stack: int, count: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Random windows (count, window, C, H, W) uint8 and their hidden actions (count, window - stack).

    The first observation of a window ends at a frame >= stack - 1, so no padding is needed.
    """
    rng = np.random.default_rng(seed)
    unroll = window - stack
    out = np.empty((count, window, *frames[0].shape[-1:], *frames[0].shape[1:3]), dtype=np.uint8)
    acts = np.empty((count, unroll), dtype=np.int64)
    for i in range(count):
        e = int(rng.integers(len(frames)))
        start = int(rng.integers(0, len(frames[e]) - window + 1))
        out[i] = frames[e][start : start + window].transpose(0, 3, 1, 2)
        # Transition t of the window goes from frame start+stack-1+t to the next one.
        acts[i] = actions[e][start + stack - 1 : start + stack - 1 + unroll]
    return out, acts
