"""The learner: schedule, learning rates of pretrained parts, masked losses, priorities, target refresh."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ficc_zoo.config import FICCConfig
from ficc_zoo.ez.config import EZConfig
from ficc_zoo.ez.learner import Learner, lr_factor
from ficc_zoo.ez.networks import EZNetwork
from ficc_zoo.ez.reanalyze import Batch
from ficc_zoo.model import FICCModel


@pytest.fixture(autouse=True)
def _one_thread() -> object:
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _batch(cfg: EZConfig, b: int, num_actions: int, rng: np.random.Generator) -> Batch:
    k = cfg.unroll_steps
    if cfg.is_vector:
        obs = rng.normal(size=(b, k + 1, cfg.vector_obs_dim)).astype(np.float32)
    else:
        obs = rng.integers(0, 255, size=(b, k + 1, *cfg.obs.shape), dtype=np.uint8)
    mask = np.ones((b, k + 1), np.float32)
    mask[0, 3:] = 0  # sample 0 ends after two steps
    pol = rng.dirichlet(np.ones(num_actions), size=(b, k + 1)).astype(np.float32)
    return Batch(
        obs=obs,
        actions=rng.integers(0, num_actions, size=(b, k)),
        mask=mask,
        policy_mask=mask.copy(),
        target_value=rng.normal(3.0, 1.0, size=(b, k + 1)).astype(np.float32) * mask,
        target_value_prefix=np.cumsum(np.ones((b, k), np.float32), 1),
        target_policy=pol,
        weights=np.ones(b, np.float32),
        ids=np.arange(b),
    )


def test_ez_learning_rate_schedule() -> None:
    cfg = EZConfig.preset("atari100k")
    assert lr_factor(cfg, 0) == pytest.approx(1 / 1000)
    assert lr_factor(cfg, 499) == pytest.approx(0.5)
    assert lr_factor(cfg, 1000) == 1.0 and lr_factor(cfg, 100_999) == 1.0
    assert lr_factor(cfg, 101_000) == pytest.approx(0.1)
    assert lr_factor(cfg.with_overrides(lr_schedule="constant"), 0) == 1.0


def test_pretrained_parts_train_at_their_own_rate() -> None:
    fcfg = FICCConfig.preset("tiny")
    cfg = EZConfig.preset("tiny", ficc=fcfg, lr_schedule="constant")
    net = EZNetwork(cfg, 4, fcfg.num_codes, fcfg.code_dim)
    net.load_ficc(FICCModel(fcfg).state_dict())
    learner = Learner(cfg, net, set(net.pretrained_parameter_names()))
    groups = {g["lr"]: sum(p.numel() for p in g["params"]) for g in learner.optimizer.param_groups}
    assert set(groups) == {0.2, 0.05}
    pre = sum(p.numel() for n, p in net.named_parameters() if n.startswith(("representation.", "dynamics.")))
    assert groups[0.05] == pre


def test_train_step_lowers_the_loss_and_returns_priorities() -> None:
    torch.manual_seed(0)
    cfg = EZConfig.preset("cartpole", batch_size=16, target_update_interval=3, selfplay_update_interval=2)
    learner = Learner(cfg, EZNetwork(cfg, 2), seed=0)
    batch = _batch(cfg, 16, 2, np.random.default_rng(0))
    prio, first = learner.train_step(batch)
    assert prio.shape == (16,) and np.all(prio > 0)
    # Zero-initialised value head: V = 0, so the priority is |target| + eps.
    assert np.allclose(prio, np.abs(batch.target_value[:, 0]) + 1e-6, atol=1e-3)
    online = lambda: [p.detach().clone() for p in learner.net.state_dict().values()]  # noqa: E731
    for _ in range(29):
        _, last = learner.train_step(batch)
    assert last["loss/total"] < first["loss/total"]
    assert last["train/grad_norm"] >= 0
    # 30 steps: target refreshed at step 30 (interval 3), self-play copy at step 30 (interval 2).
    for copy in (learner.target_net, learner.selfplay_net):
        assert all(torch.equal(a, b) for a, b in zip(online(), copy.state_dict().values()))
    learner.train_step(batch)
    assert not all(torch.equal(a, b) for a, b in zip(online(), learner.target_net.state_dict().values()))


def test_masked_positions_do_not_matter() -> None:
    cfg = EZConfig.preset("cartpole", batch_size=4, augmentation=False)
    rng = np.random.default_rng(1)
    batch = _batch(cfg, 4, 2, rng)
    other = _batch(cfg, 4, 2, np.random.default_rng(1))
    other.target_value[0, 3:] = 123.0
    other.target_policy[0, 3:] = np.array([1.0, 0.0])
    other.target_value_prefix[0, 2:] = 55.0
    losses = []
    for b in (batch, other):
        torch.manual_seed(0)
        learner = Learner(cfg, EZNetwork(cfg, 2), seed=0)
        losses.append(learner.train_step(b)[1]["loss/total"])
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)


def test_learner_state_round_trip() -> None:
    torch.manual_seed(0)
    cfg = EZConfig.preset("tiny", batch_size=4, num_simulations=2)
    batch = _batch(cfg, 4, 3, np.random.default_rng(0))
    a = Learner(cfg, EZNetwork(cfg, 3), seed=5)
    a.train_step(batch)
    tensors, meta = a.state()
    torch.manual_seed(1)
    b = Learner(cfg, EZNetwork(cfg, 3), seed=5)
    b.load_state(tensors, meta)
    pa, _ = a.train_step(batch)
    pb, _ = b.train_step(batch)
    assert np.array_equal(pa, pb)
    assert all(torch.equal(x, y) for x, y in zip(a.net.state_dict().values(), b.net.state_dict().values()))
