"""``ficc collect`` records ALE games (and any rgb_array env) losslessly, with labels and identifiability."""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
from ficc_zoo.cli.main import main

from ficc_zoo.config import ObsConfig
from ficc_zoo.data import collect, ingest
from ficc_zoo.data.collect import effect_groups, identifiability_ceiling, make_env, probe_action_effects
from ficc_zoo.data.video import read_video
from ficc_zoo.errors import DataError, EnvError
from ficc_zoo.preprocess import preprocess_frame

RAW = ObsConfig(height=210, width=160, grayscale=False, frame_stack=4)


def _check_recording(out: Path, env_id: str, num_actions: int) -> dict:
    meta = json.loads((out / "collect.json").read_text())
    assert meta["env_id"] == env_id and meta["num_actions"] == num_actions and meta["frame_skip"] == 4
    assert meta["sticky_actions"] == 0.0 and len(meta["action_meanings"]) == num_actions
    for ep in meta["episodes"]:
        frames = list(read_video(out / ep["file"]))
        assert len(frames) == ep["frames"] == ep["steps"] + 1 and frames[0].shape == (210, 160, 3)
        with np.load(out / ep["labels"]) as z:
            actions, rewards, terminals = z["actions"], z["rewards"], z["terminals"]
        assert len(actions) == len(rewards) == len(terminals) == ep["frames"]
        assert actions[-1] == -1 and ((actions[:-1] >= 0) & (actions[:-1] < num_actions)).all()
        assert float(rewards.sum()) == ep["return"] and terminals[-1] == ep["terminated"]
    ident = json.loads((out / "identifiability.json").read_text())
    assert ident["num_actions"] == num_actions and ident["samples"]
    for sample in ident["samples"]:
        flat = sorted(a for g in sample["groups"] for a in g)
        assert flat == list(range(num_actions)), "groups must partition the action set"
        ep = meta["episodes"][sample["episode"]]
        assert 0 <= sample["t"] < ep["steps"]
    groups = [s["groups"] for s in ident["samples"]]
    assert ident["ceiling"] == pytest.approx(np.mean([len(g) / num_actions for g in groups]))
    # Some actions are told apart and some are not: the bound is strictly between chance and 1.
    assert 1 / num_actions < ident["ceiling"] < 1
    return meta


@pytest.mark.parametrize(("env_id", "num_actions"), [("ALE/Breakout-v5", 4), ("PongNoFrameskip-v4", 6)])
def test_collect_ale_with_labels_and_ingest(tmp_path: Path, env_id: str, num_actions: int) -> None:
    out = tmp_path / "rec"
    code = main(
        ["collect", env_id, "--steps", "250", "--out", str(out), "--labels", "--seed", "1",
         "--identifiability-samples", "40", "--max-episode-steps", "150"]
    )  # fmt: skip
    assert code == 0
    meta = _check_recording(out, env_id, num_actions)
    assert meta["steps"] == 250 and len(meta["episodes"]) >= 2
    # The recording ingests as it is, with its labels lined up with its frames.
    store = ingest(out, tmp_path / "store", RAW)
    assert store.meta["source_kind"] == "collect" and store.num_frames == meta["frames"]
    assert store.labels is not None
    first = meta["episodes"][0]
    with np.load(out / first["labels"]) as z:
        np.testing.assert_array_equal(store.labels["actions"][: first["frames"]], z["actions"])
    np.testing.assert_array_equal(
        store.frames(np.arange(first["frames"])), np.stack(list(read_video(out / first["file"])))
    )


def test_probe_matches_the_real_step_and_leaves_the_game_untouched() -> None:
    probed, twin = make_env("ALE/Breakout-v5"), make_env("ALE/Breakout-v5")
    obs_a, _ = probed.env.reset(seed=3)
    obs_b, _ = twin.env.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    actions = [1, 2, 2, 3, 0, 1, 3, 3, 2, 1]
    for t, action in enumerate(actions):
        effects = probe_action_effects(probed.env, 4)
        obs_a, *_ = probed.env.step(action)
        obs_b, *_ = twin.env.step(action)
        np.testing.assert_array_equal(obs_a, obs_b, err_msg=f"probing changed the game at step {t}")
        np.testing.assert_array_equal(
            effects[action], obs_a, err_msg="probe frame differs from the real step"
        )
    groups = effect_groups(effects)
    assert sorted(a for g in groups for a in g) == [0, 1, 2, 3]
    assert identifiability_ceiling([[[0, 1], [2], [3]]], 4) == 0.75
    probed.env.close()
    twin.env.close()


def test_policies_and_determinism(tmp_path: Path) -> None:
    def actions(out: Path) -> np.ndarray:
        meta = json.loads((out / "collect.json").read_text())
        return np.concatenate([np.load(out / ep["labels"])["actions"][:-1] for ep in meta["episodes"]])

    kw = {"labels": True, "identifiability_samples": 0, "seed": 5}
    collect("ALE/Breakout-v5", 60, tmp_path / "a", **kw)
    collect("ALE/Breakout-v5", 60, tmp_path / "b", **kw)
    np.testing.assert_array_equal(actions(tmp_path / "a"), actions(tmp_path / "b"))
    assert not (tmp_path / "a" / "identifiability.json").exists()
    collect("ALE/Breakout-v5", 60, tmp_path / "hold", policy="epsilon:0", **kw)
    assert len(set(actions(tmp_path / "hold").tolist())) == 1  # EPS = 0 holds the first action


class _Spaces(gym.Env):
    """Only spaces: enough to build (not train) an SB3 model for the shape a policy file carries."""

    observation_space = gym.spaces.Box(0, 255, (36, 36, 2), np.uint8)  # gray x2, the smallest NatureCNN input
    action_space = gym.spaces.Discrete(4)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return np.zeros((36, 36, 2), np.uint8), {}

    def step(self, action: int):
        return np.zeros((36, 36, 2), np.uint8), 0.0, False, False, {}


def test_collect_sb3_policy(tmp_path: Path) -> None:
    import torch
    from stable_baselines3 import PPO

    # Batch-1 CNN calls: one thread is many times faster than two on a shared CPU.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _collect_with_sb3(tmp_path, PPO)
    finally:
        torch.set_num_threads(threads)


def _collect_with_sb3(tmp_path: Path, PPO: type) -> None:
    model = PPO("CnnPolicy", _Spaces(), n_steps=16, batch_size=16, seed=0, device="cpu")
    model.save(tmp_path / "ppo.zip")
    meta = collect("ALE/Breakout-v5", 20, tmp_path / "rec", policy=f"sb3:{tmp_path / 'ppo.zip'}", labels=True)
    assert meta["steps"] == 20 and meta["policy"].startswith("sb3:")
    # The recorded actions are the model's own choices on the stacked, resized frames it was built for.
    frames = list(read_video(tmp_path / "rec" / "episode_0000.mkv"))
    actions = np.load(tmp_path / "rec" / "episode_0000.labels.npz")["actions"]
    gray = [preprocess_frame(f, ObsConfig(36, 36, True, 2))[:, :, 0] for f in frames]
    for t in range(5):
        x = np.stack([gray[max(t - 1, 0)], gray[t]])  # channel-first, as SB3 saved the space
        assert actions[t] == int(model.predict(x, deterministic=True)[0])


class _Dots(gym.Env):
    """A tiny rgb_array env (no pygame needed): a dot moves left or right."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.action_space = gym.spaces.Discrete(2)
        self.observation_space = gym.spaces.Box(0, 15, (1,), np.int64)
        self.x = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.x = 8
        return np.array([self.x]), {}

    def step(self, action: int):
        self.x = int(np.clip(self.x + (1 if action else -1), 0, 15))
        return np.array([self.x]), 1.0, self.x in (0, 15), False, {}

    def render(self) -> np.ndarray:
        frame = np.zeros((16, 16, 3), np.uint8)
        frame[8, self.x] = 255
        return frame


def test_collect_any_rgb_array_env(tmp_path: Path) -> None:
    gym.register("FiccTestDots-v0", entry_point=_Dots, max_episode_steps=30)
    meta = collect("FiccTestDots-v0", 50, tmp_path / "rec", labels=True, seed=0)
    assert (
        meta["frame_skip"] == 1
        and meta["fps"] == 10
        and not (tmp_path / "rec" / "identifiability.json").exists()
    )
    ep = meta["episodes"][0]
    frames = np.stack(list(read_video(tmp_path / "rec" / ep["file"])))
    actions = np.load(tmp_path / "rec" / ep["labels"])["actions"]
    xs = frames[:, 8].argmax(axis=1)[:, 0]
    # The video shows exactly what the recorded actions did.
    np.testing.assert_array_equal(np.diff(xs), np.where(actions[:-1] == 1, 1, -1))
    assert xs[0] == 8


def test_collect_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(
        EnvError, match=r"unknown environment id 'ALE/Breakuot-v5'; did you mean ALE/Breakout-v5"
    ):
        collect("ALE/Breakuot-v5", 10, tmp_path / "x")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "file").write_text("x")
    with pytest.raises(DataError, match="not empty"):
        collect("ALE/Breakout-v5", 10, tmp_path / "busy")
    with pytest.raises(EnvError, match="epsilon must be"):
        collect("ALE/Breakout-v5", 10, tmp_path / "y", policy="epsilon:2")
    assert not (tmp_path / "y").exists()
    assert main(["collect", "NoSuchGame-v9", "--steps", "5", "--out", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: unknown environment id 'NoSuchGame-v9'")
