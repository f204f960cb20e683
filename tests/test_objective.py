"""The FICC objective learns hidden actions from frames alone, and its broken variants do not.

A synthetic game (``ficc_zoo.synthetic.SpriteGame``): an agent square moved by hidden actions and a
distractor square of the same size that bounces on its own. The model sees frames only; NMI between
its LAG codes and the hidden actions is measured on held-out episodes. The threshold is set so that an
untrained LAG (random features of the state pair), a broken objective (no cycle consistency and no
difference reconstruction: the LAG only feels the VQ terms), LAG-D (no VQ bottleneck: the shortcut of
section 4.2) and a collapsed codebook all fall below it.

Measured with this file (500 steps, one thread): full 0.397, broken objective 0.317, LAG-D 0.286,
untrained ~0.17, collapsed 0. Training runs on one thread so the numbers do not depend on how many
cores the machine has (reduction order changes a 500-step trajectory).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ficc_zoo import FICCConfig, FICCModel, ObsConfig
from ficc_zoo.metrics import nmi
from ficc_zoo.synthetic import SpriteGame, windows

SIZE = 32
STEPS = 500
BATCH = 16
THRESHOLD = 0.35
GAME = SpriteGame(size=SIZE, agent=8, distractor=8, step=4)


def config(**overrides: object) -> FICCConfig:
    obs = ObsConfig(height=SIZE, width=SIZE, grayscale=True, frame_stack=4)
    return FICCConfig.preset("tiny", obs=obs, **overrides)


def train(cfg: FICCConfig, steps: int) -> FICCModel:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train(cfg, steps)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: FICCConfig, steps: int) -> FICCModel:
    torch.manual_seed(0)
    frames, actions = GAME.dataset(episodes=40, length=60, seed=1)
    window = cfg.unroll_steps + cfg.obs.frame_stack
    model = FICCModel(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for step in range(steps):
        x, _ = windows(frames, actions, window, cfg.obs.frame_stack, BATCH, seed=step)
        loss = model.loss(torch.from_numpy(x))
        opt.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
    return model.eval()


def held_out_nmi(model: FICCModel) -> float:
    cfg = model.config
    frames, actions = GAME.dataset(episodes=10, length=60, seed=99)
    x, a = windows(frames, actions, cfg.unroll_steps + cfg.obs.frame_stack, cfg.obs.frame_stack, 256, seed=7)
    with torch.no_grad():
        codes = model.loss(torch.from_numpy(x)).codes
    return nmi(codes.flatten().numpy(), a.flatten())


@pytest.fixture(scope="module")
def trained() -> FICCModel:
    return train(config(), STEPS)


def test_lag_codes_recover_hidden_actions(trained: FICCModel) -> None:
    score = held_out_nmi(trained)
    untrained = held_out_nmi(FICCModel(config()).eval())
    assert score > THRESHOLD, f"NMI {score:.3f} after {STEPS} steps"
    assert untrained < THRESHOLD, f"untrained NMI {untrained:.3f}"
    assert score > untrained + 0.05


def test_broken_objective_lag_d_and_collapsed_codebook_fail_the_threshold(trained: FICCModel) -> None:
    broken = held_out_nmi(train(config(consistency_weight=0.0, diff_weight=0.0), STEPS))
    assert broken < THRESHOLD, f"broken objective NMI {broken:.3f}"
    lag_d = held_out_nmi(train(config(quantize=False), STEPS))
    assert lag_d < THRESHOLD, f"LAG-D NMI {lag_d:.3f}"
    collapsed = held_out_nmi(train(config(num_codes=1), 20))
    assert collapsed < THRESHOLD and np.isclose(collapsed, 0.0)
    assert held_out_nmi(trained) > lag_d
