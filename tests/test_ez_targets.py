"""n-step value targets, value-prefix targets, masks at episode ends, adaptive TD, reanalysis."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ficc_zoo.ez.config import EZConfig
from ficc_zoo.ez.networks import EZNetwork
from ficc_zoo.ez.reanalyze import make_batch
from ficc_zoo.ez.replay import FrameCodec, GameBlock, ReplayBuffer, Sample
from ficc_zoo.ez.targets import adaptive_td, plan_targets

GAMMA = 0.5


def _cfg(**kw: object) -> EZConfig:
    base = dict(discount=GAMMA, unroll_steps=3, td_steps=2, lstm_horizon=2, auto_td_steps=0, block_size=10)
    base.update(kw)
    return EZConfig.preset("cartpole", **base)


def _block(n: int, terminal: bool, sample_len: int | None = None) -> GameBlock:
    codec = FrameCodec((4,), "float32", 0)
    return GameBlock(
        frames=[codec.encode(np.full(4, i, dtype=np.float32)) for i in range(n + 1)],
        actions=np.arange(n, dtype=np.int64) % 2,
        rewards=np.arange(1, n + 1, dtype=np.float32),  # r_j = j + 1
        root_values=np.zeros(n, dtype=np.float32),
        policies=np.tile(np.array([0.3, 0.7], dtype=np.float32), (n, 1)),
        sample_len=sample_len or n,
        terminal=terminal,
    )


def _sample(block_idx: list[int], pos: list[int], ids: list[int] | None = None) -> Sample:
    n = len(pos)
    return Sample(
        np.array(block_idx),
        np.array(pos),
        np.array(ids if ids is not None else [0] * n),
        np.ones(n, np.float32),
    )


def test_value_targets_respect_the_episode_end() -> None:
    cfg = _cfg()
    block = _block(4, terminal=True)  # obs 0..4, o_4 terminal, rewards 1,2,3,4
    plan = plan_targets(
        [block], _sample([0], [1]), cfg, next_id=4, num_actions=2, rng=np.random.default_rng(0)
    )
    # positions 1,2,3,4: masks (obs exists while <= 4) and policies (while < 4)
    assert plan.mask[0].tolist() == [1, 1, 1, 1]
    assert plan.policy_mask[0].tolist() == [1, 1, 1, 0]
    assert plan.actions[0].tolist() == [1, 0, 1]
    # n-step (td 2) with r_j = j + 1: p=1: r1 + g r2 + g^2 V(o3); p=2 and p=3 reach the terminal o_4,
    # so they have no bootstrap; p=4 is the terminal observation itself (value 0).
    v = np.array([[10.0, 20.0, 30.0, 40.0]])
    z = plan.value_targets(v)
    assert plan.bootstrap_positions[0].tolist() == [3, -1, -1, -1]
    assert z[0].tolist() == pytest.approx([2 + GAMMA * 3 + GAMMA**2 * 10, 3 + GAMMA * 4, 4, 0])
    # Value prefix with horizon 2: step 1: r1; step 2: r1 + r2; step 3: new horizon, r3.
    assert plan.value_prefix[0].tolist() == [2, 5, 4]


def test_past_the_data_everything_is_masked_and_truncation_bootstraps() -> None:
    cfg = _cfg()
    block = _block(3, terminal=False)  # time limit: o_3 exists and is not terminal
    plan = plan_targets(
        [block], _sample([0], [2]), cfg, next_id=3, num_actions=2, rng=np.random.default_rng(0)
    )
    assert plan.mask[0].tolist() == [1, 1, 0, 0]
    assert plan.policy_mask[0].tolist() == [1, 0, 0, 0]
    assert plan.obs_positions[0].tolist() == [2, 3, 3, 3]
    # p=2: r2 + g V(o3) (block ends, not terminal); p=3: V(o3) itself
    assert plan.bootstrap_positions[0, :2].tolist() == [3, 3]
    z = plan.value_targets(np.array([[0.0, 8.0, 99.0, 99.0]]))
    assert z[0].tolist() == pytest.approx([3 + GAMMA * 0.0, 8.0, 0.0, 0.0])


def test_padding_lets_targets_cross_a_block_cut() -> None:
    cfg = _cfg()
    block = _block(6, terminal=False, sample_len=3)  # 3 sampleable steps + 3 padding steps
    plan = plan_targets(
        [block], _sample([0], [2]), cfg, next_id=3, num_actions=2, rng=np.random.default_rng(0)
    )
    assert plan.mask[0].tolist() == [1, 1, 1, 1]
    assert plan.bootstrap_positions[0].tolist() == [4, 5, 6, 6]


def test_adaptive_td_horizon() -> None:
    cfg = EZConfig.preset("atari100k")
    ages = np.array([0, 29_999, 30_000, 60_000, 119_999, 10**7])
    assert adaptive_td(cfg, ages).tolist() == [5, 5, 4, 3, 2, 1]
    cfg2 = _cfg(td_steps=3, auto_td_steps=10)
    plan = plan_targets(
        [_block(8, True)],
        _sample([0, 0], [0, 0], ids=[95, 70]),
        cfg2,
        next_id=100,
        num_actions=2,
        rng=np.random.default_rng(0),
    )
    assert plan.td_steps.tolist() == [3, 1]
    assert plan.bootstrap_positions[:, 0].tolist() == [3, 1]


def test_reanalysis_searches_with_the_target_network() -> None:
    torch.manual_seed(0)
    cfg = _cfg(num_simulations=6, reanalyze_ratio=0.5)
    buf = ReplayBuffer(FrameCodec((4,), "float32", 0), 1, capacity=100, alpha=0.6)
    buf.push(_block(8, terminal=True))
    net = EZNetwork(cfg, 2).eval()
    sample = _sample([0, 0], [1, 5], ids=[1, 5])
    batch = make_batch(buf, sample, cfg, net, 2, np.random.default_rng(0))
    # Row 0 reanalysed: visit distributions of 6 simulations; row 1 keeps the stored policy.
    counts = batch.target_policy[0, :3] * 6
    assert np.allclose(counts, np.round(counts)) and np.allclose(batch.target_policy[0, :3].sum(-1), 1)
    assert np.allclose(batch.target_policy[1, :3], [0.3, 0.7])
    assert np.all(batch.target_policy[1, 3] == 0)  # o_8 is terminal: no policy target
    # A zero-initialised value head bootstraps 0: targets are plain discounted reward sums.
    assert batch.target_value[0, 0] == pytest.approx(2 + GAMMA * 3, rel=1e-5)
    assert batch.obs.shape == (2, 4, 4) and batch.obs[1, 3, 0] == 8
