"""Index arithmetic of EfficientZero's training targets for a sampled batch (no networks involved).

For a sample at position t of a block with n steps (observations 0..n) and unroll step k = 0..K:

- the observation o_{t+k} exists while t+k <= n (``mask``); past the block's data it is masked;
- the policy target exists while t+k < n (``policy_mask``): there is no search at the last observation;
- the value-prefix target of step k >= 1 is the undiscounted sum of rewards since the start of the
  current LSTM horizon, r_h + ... + r_{t+k-1} with h = t + horizon * floor((k - 1) / horizon);
- the value target is the n-step return z = sum_{i<m} gamma^i r_{t+k+i} + gamma^m V(o_{t+k+m}) with
  m = min(td, n - t - k), where the bootstrap term is dropped when o_n ends the episode (terminal) and
  V comes from the target network; td is EfficientZero's adaptive horizon
  clip(td_steps - age // auto_td_steps, 1, td_steps), age counted in transitions since insertion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import EZConfig
from .replay import GameBlock, Sample


@dataclass
class TargetPlan:
    """What a batch needs, before any network runs. Shapes: B samples, K unroll steps."""

    #: Block position of o_{t+k}, clamped to n where masked (B, K+1).
    obs_positions: np.ndarray
    mask: np.ndarray
    policy_mask: np.ndarray
    #: a_{t+k}; uniformly random past the data (B, K).
    actions: np.ndarray
    #: Value-prefix targets of steps 1..K (B, K).
    value_prefix: np.ndarray
    #: sum_{i<m} gamma^i r_{t+k+i} (B, K+1).
    reward_sums: np.ndarray
    #: Block position whose target-network value is bootstrapped, -1 for none (B, K+1).
    bootstrap_positions: np.ndarray
    #: gamma^m for the bootstrap (B, K+1).
    bootstrap_discounts: np.ndarray
    #: TD horizon used per sample (B,).
    td_steps: np.ndarray

    def value_targets(self, bootstrap_values: np.ndarray) -> np.ndarray:
        """z (B, K+1) from V(o) at ``bootstrap_positions`` (entries at -1 are ignored), masked."""
        boot = np.where(self.bootstrap_positions >= 0, bootstrap_values * self.bootstrap_discounts, 0.0)
        return ((self.reward_sums + boot) * self.mask).astype(np.float32)


def adaptive_td(cfg: EZConfig, ages: np.ndarray) -> np.ndarray:
    """clip(td_steps - age // auto_td_steps, 1, td_steps) (constant td_steps when disabled)."""
    if cfg.auto_td_steps <= 0:
        return np.full(np.shape(ages), cfg.td_steps, dtype=np.int64)
    return np.clip(cfg.td_steps - np.asarray(ages) // cfg.auto_td_steps, 1, cfg.td_steps).astype(np.int64)


def plan_targets(
    blocks: list[GameBlock],
    sample: Sample,
    cfg: EZConfig,
    next_id: int,
    num_actions: int,
    rng: np.random.Generator,
) -> TargetPlan:
    b_count = len(sample.ids)
    k_len = cfg.unroll_steps
    gamma = cfg.discount
    horizon = cfg.lstm_horizon
    td = adaptive_td(cfg, next_id - sample.ids)
    obs_pos = np.zeros((b_count, k_len + 1), dtype=np.int64)
    mask = np.zeros((b_count, k_len + 1), dtype=np.float32)
    policy_mask = np.zeros((b_count, k_len + 1), dtype=np.float32)
    actions = rng.integers(0, num_actions, size=(b_count, k_len), dtype=np.int64)
    prefix = np.zeros((b_count, k_len), dtype=np.float32)
    reward_sums = np.zeros((b_count, k_len + 1), dtype=np.float64)
    boot_pos = np.full((b_count, k_len + 1), -1, dtype=np.int64)
    boot_disc = np.zeros((b_count, k_len + 1), dtype=np.float64)
    for i, (bi, t) in enumerate(zip(sample.blocks.tolist(), sample.positions.tolist())):
        block = blocks[bi]
        n = block.num_steps
        r = block.rewards.astype(np.float64)
        a_end = min(t + k_len, n)
        actions[i, : a_end - t] = block.actions[t:a_end]
        for k in range(k_len + 1):
            p = t + k
            obs_pos[i, k] = min(p, n)
            if p > n:
                continue
            mask[i, k] = 1.0
            if p < n:
                policy_mask[i, k] = 1.0
            if k >= 1:
                h = t + horizon * ((k - 1) // horizon)
                prefix[i, k - 1] = r[h:p].sum()
            end = min(p + int(td[i]), n)
            reward_sums[i, k] = float(np.sum(r[p:end] * gamma ** np.arange(end - p)))
            if end < n or not block.terminal:
                boot_pos[i, k] = end
                boot_disc[i, k] = gamma ** (end - p)
        # Past the data the value-prefix target stays at the episode's last sum (masked anyway).
        for k in range(1, k_len + 1):
            if t + k > n:
                prefix[i, k - 1] = prefix[i, k - 2] if k >= 2 else 0.0
    return TargetPlan(obs_pos, mask, policy_mask, actions, prefix, reward_sums, boot_pos, boot_disc, td)


__all__ = ["TargetPlan", "adaptive_td", "plan_targets"]
