"""The EfficientZero Atari protocol builders: shapes, single/vector parity, life loss, limits, ids."""

from __future__ import annotations

import numpy as np
import pytest

from ficc_zoo import FICCConfig, ObsConfig
from ficc_zoo.envs import make_atari_env, make_atari_vector_env, parse_atari_id
from ficc_zoo.errors import EnvError

TINY = FICCConfig.preset("tiny").obs  # 64x64 gray x4
RGB = ObsConfig(height=32, width=32, grayscale=False, frame_stack=2)


@pytest.mark.parametrize("obs", [TINY, RGB], ids=["gray", "rgb"])
def test_observations_follow_obs_config(obs: ObsConfig) -> None:
    env = make_atari_env("BreakoutNoFrameskip-v4", obs, train=True, seed=0)
    o, _ = env.reset(seed=0)
    assert env.observation_space.shape == obs.shape == o.shape
    assert o.dtype == np.uint8
    # Zero padding right after a real reset: only the newest frame is non-zero.
    frame = obs.frame_channels
    assert not o[:-frame].any() and o[-frame:].any()
    venv = make_atari_vector_env("BreakoutNoFrameskip-v4", obs, 2, train=True, seed=0)
    vo, _ = venv.reset(seed=0)
    assert vo.shape == (2, *obs.shape)
    assert venv.single_observation_space.shape == obs.shape
    env.close()
    venv.close()


def drive(train: bool, obs: ObsConfig, steps: int) -> tuple[int, list[tuple[int, bool, bool]]]:
    """Step the gymnasium single env and the ale-py vector env side by side; count differing steps."""
    env = make_atari_env("BreakoutNoFrameskip-v4", obs, train=train, noop_max=0, max_episode_steps=60)
    venv = make_atari_vector_env(
        "BreakoutNoFrameskip-v4", obs, 1, train=train, noop_max=0, max_episode_steps=60
    )
    so, _ = env.reset(seed=0)
    vo, _ = venv.reset(seed=0)
    rng = np.random.default_rng(1)
    done, mismatches, ends = False, 0, []
    for t in range(steps):
        action = int(rng.integers(0, 4))
        if done:
            # The single env's reset after a lost life is a NOOP step; the vector env plays its action.
            vo, vr, vterm, vtrunc, _ = venv.step(np.array([0]))
            so, _ = env.reset()
            sr, sterm, strunc = 0.0, False, False
        else:
            vo, vr, vterm, vtrunc, _ = venv.step(np.array([action]))
            so, sr, sterm, strunc, _ = env.step(action)
        done = sterm or strunc
        if done:
            ends.append((t, bool(sterm), bool(strunc)))
        same = np.array_equal(vo[0], so) and vr[0] == sr and vterm[0] == sterm and vtrunc[0] == strunc
        mismatches += not same
    return mismatches, ends


@pytest.mark.parametrize("train", [True, False], ids=["train", "test"])
def test_single_and_vector_envs_are_pixel_identical(train: bool) -> None:
    mismatches, ends = drive(train, TINY, 160)
    assert mismatches == 0
    assert ends, "the run should cross at least one episode end"
    # 60-step limit (counted in emulator frames, as ale-py does) truncates.
    assert any(trunc for _, _, trunc in ends)
    if train:
        assert any(term for _, term, _ in ends), "a lost life should end a training episode"


def test_training_life_loss_continues_the_game_and_clips_rewards() -> None:
    env = make_atari_env("BreakoutNoFrameskip-v4", TINY, train=True, seed=3)
    env.reset(seed=3)
    rewards, lives = [], []
    for _ in range(400):
        _, r, term, trunc, info = env.step(env.action_space.sample())
        rewards.append(r)
        if term or trunc:
            lives.append(info["lives"])
            env.reset()
    assert set(rewards) <= {-1.0, 0.0, 1.0}
    # Episodes end at each lost life while the game (5 lives) goes on.
    assert 4 in lives and 3 in lives


def test_ids() -> None:
    assert parse_atari_id("MsPacmanNoFrameskip-v4").rom == "ms_pacman"  # type: ignore[union-attr]
    assert parse_atari_id("ALE/UpNDown-v5").rom == "up_n_down"  # type: ignore[union-attr]
    assert parse_atari_id("CartPole-v1") is None
    with pytest.raises(EnvError, match="BreakoutNoFrameskip-v4"):
        parse_atari_id("BreakoutDeterministic-v4")
    with pytest.raises(EnvError, match="no ROM"):
        parse_atari_id("NotAGameNoFrameskip-v4")
    with pytest.raises(EnvError, match="not an Atari id"):
        make_atari_env("CartPole-v1", TINY, train=True)


def test_v5_ids_are_forced_onto_the_protocol() -> None:
    with pytest.warns(UserWarning, match="repeat_action_probability=0"):
        env = make_atari_env("ALE/Breakout-v5", TINY, train=False)
    ale_env = env.unwrapped
    assert ale_env._frameskip == 1  # type: ignore[attr-defined]
    assert ale_env.ale.getFloat("repeat_action_probability") == 0.0  # type: ignore[attr-defined]
    env.close()
