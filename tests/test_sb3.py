"""Stable-Baselines3: PPO on a FICC-wrapped env, and the pretrained R as a (frozen or trainable) extractor."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from stable_baselines3 import PPO

from ficc_zoo import FICCConfig, FICCModel, make_env
from ficc_zoo.envs import make_atari_env
from ficc_zoo.errors import EnvError
from ficc_zoo.sb3 import FICCFeaturesExtractor

GAME = "BreakoutNoFrameskip-v4"
PPO_KW: dict[str, Any] = {"n_steps": 32, "batch_size": 16, "n_epochs": 1, "seed": 0, "device": "cpu"}


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread() -> Any:
    # Tiny networks at batch <= 32: a second thread only adds spinning on a shared machine.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return FICCModel(FICCConfig.preset("tiny")).save_pretrained(tmp_path_factory.mktemp("sb3") / "tiny")


def test_ppo_trains_on_the_wrapped_env(tiny_dir: Path) -> None:
    env = make_env(GAME, model=tiny_dir, seed=0)
    agent = PPO("MlpPolicy", env, **PPO_KW)
    before = [p.detach().clone() for p in agent.policy.parameters()]
    agent.learn(total_timesteps=64)
    assert agent.num_timesteps == 64
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.policy.parameters()))
    # The wrapper kept counting transitions for the adapter while PPO collected them.
    assert env.adapter.total >= 64
    action, _ = agent.predict(env.reset(seed=1)[0], deterministic=True)
    assert env.action_space.contains(int(action))


@pytest.mark.parametrize("trainable", [False, True], ids=["frozen", "trainable"])
def test_features_extractor_embeds_pretrained_r(tiny_dir: Path, trainable: bool) -> None:
    model = FICCModel.from_pretrained(tiny_dir)
    env = make_atari_env(GAME, model.config.obs, train=True, seed=0)
    policy_kwargs = {
        "features_extractor_class": FICCFeaturesExtractor,
        "features_extractor_kwargs": {"model": str(tiny_dir), "trainable": trainable},
    }
    agent = PPO("CnnPolicy", env, policy_kwargs=policy_kwargs, **PPO_KW)
    extractor = agent.policy.features_extractor
    assert isinstance(extractor, FICCFeaturesExtractor)
    assert extractor.features_dim == 32 * 4 * 4
    # Before training, the extractor is exactly the checkpoint's R (SB3 feeds pixels / 255).
    obs = torch.randint(0, 256, (2, *model.config.obs.shape), dtype=torch.uint8)
    extractor.eval()
    with torch.no_grad():
        torch.testing.assert_close(extractor(obs.float() / 255), model.encode(obs).flatten(1))
    r_before = {k: v.clone() for k, v in extractor.representation.state_dict().items()}
    agent.learn(total_timesteps=64)
    r_after = extractor.representation.state_dict()
    changed = any(not torch.equal(r_before[k], r_after[k]) for k in r_before)
    # Frozen: weights and BatchNorm statistics stay pretrained; trainable: PPO updates them.
    assert changed == trainable
    assert all(p.requires_grad == trainable for p in extractor.representation.parameters())


def test_features_extractor_refuses_other_observations(tiny_dir: Path) -> None:
    from gymnasium import spaces

    with pytest.raises(EnvError, match="pixel observations"):
        FICCFeaturesExtractor(spaces.Box(0, 255, (3, 84, 84), "uint8"), model=tiny_dir)
