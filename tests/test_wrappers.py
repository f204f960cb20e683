"""FICC wrappers and make_env: checkers, latents and latent actions, adapter, vector autoreset, errors."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from ficc_zoo import ActionAdapter, FICCConfig, FICCModel, make_env
from ficc_zoo.envs import preprocess_image_env
from ficc_zoo.errors import CheckpointError, EnvError
from ficc_zoo.wrappers import FICCVectorWrapper, FICCWrapper

GAME = "BreakoutNoFrameskip-v4"


class ImageEnv(gym.Env[np.ndarray, Any]):
    """A small non-Atari env with RGB frames that depend on the action, episodes of 6 steps."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, continuous: bool = False, render_mode: str | None = None) -> None:
        self.observation_space = spaces.Box(0, 255, (48, 40, 3), np.uint8)
        self.action_space: spaces.Space[Any] = (
            spaces.Box(-1, 1, (2,), np.float32) if continuous else spaces.Discrete(3)
        )
        self.render_mode = render_mode
        self._t = 0
        self._frame = np.zeros((48, 40, 3), np.uint8)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._t = 0
        self._frame = self.np_random.integers(0, 256, (48, 40, 3), dtype=np.uint8)
        return self._frame.copy(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._t += 1
        self._frame = np.roll(self._frame, int(action) + 1, axis=1)
        return self._frame.copy(), float(action), self._t >= 6, False, {}

    def render(self) -> np.ndarray:
        return self._frame.copy()


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread() -> Any:
    # Batch-1..8 inference gains nothing from a second thread, and on a shared machine its spinning costs.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = FICCModel(FICCConfig.preset("tiny"))
    return model.save_pretrained(tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.fixture(scope="module")
def tiny(tiny_dir: Path) -> FICCModel:
    return FICCModel.from_pretrained(tiny_dir)


def run_checkers(env: gym.Env) -> None:
    with warnings.catch_warnings():
        # Both checkers warn about wrapped envs and non-image 3-D latents; errors are what matter.
        warnings.simplefilter("ignore")
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env, warn=True, skip_render_check=True)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"include_pixels": True}, {"latent_actions": True}],
    ids=["latent", "latent+pixels", "latent-actions"],
)
def test_single_wrapper_passes_both_checkers(tiny_dir: Path, kwargs: dict[str, Any]) -> None:
    env = make_env(GAME, model=tiny_dir, seed=0, **kwargs)
    state_space = spaces.Box(-np.inf, np.inf, (32, 4, 4), np.float32)
    if kwargs.get("include_pixels"):
        assert env.observation_space == spaces.Dict(
            {"latent": state_space, "pixels": spaces.Box(0, 255, (4, 64, 64), np.uint8)}
        )
    else:
        assert env.observation_space == state_space
    if kwargs.get("latent_actions"):
        assert env.action_space == spaces.Discrete(20)
    run_checkers(env)
    env.close()


def test_latents_and_latent_actions_come_from_the_model(tiny_dir: Path, tiny: FICCModel) -> None:
    env = make_env(GAME, model=tiny_dir, include_pixels=True, adapter_every=5, seed=1)
    obs, _ = env.reset(seed=1)
    with torch.inference_mode():
        for t in range(8):
            action = t % 4
            nxt, _, term, trunc, info = env.step(action)
            s, s_next = (
                tiny.encode(torch.from_numpy(obs["pixels"][None])),
                tiny.encode(torch.from_numpy(nxt["pixels"][None])),
            )
            torch.testing.assert_close(torch.from_numpy(nxt["latent"]), s_next[0])
            assert info["latent_action"] == int(tiny.infer_latent_action(s, s_next).code[0])
            # The adapter is (re)built after every 5 transitions; before that there is no M(a).
            expected = env.adapter.code_for(action) if t >= 4 else -1
            assert info["adapter_code"] == expected
            obs = nxt
            assert not (term or trunc)
    assert env.adapter.total == 8
    np.testing.assert_array_equal(env.adapter.counts.sum(axis=1), [2, 2, 2, 2])


def test_reset_with_a_seed_is_reproducible(tiny_dir: Path) -> None:
    env = make_env(GAME, model=tiny_dir)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=7)
        seq = [obs]
        for a in (1, 2, 3):
            seq.append(env.step(a)[0])
        runs.append(np.stack(seq))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_saved_adapter_is_loaded_and_checked(tmp_path: Path, tiny: FICCModel) -> None:
    adapter = ActionAdapter(4, 20)
    adapter.update([0, 1, 2, 3, 3], [7, 3, 11, 5, 5])
    adapter.build()
    ckpt = tiny.save_pretrained(tmp_path / "with_adapter", adapter=adapter.to_dict())
    env = make_env(GAME, model=ckpt)
    assert env.adapter.mapping == {0: 7, 1: 3, 2: 11, 3: 5}
    env.reset(seed=0)
    assert env.step(2)[4]["adapter_code"] == 11
    # An explicit adapter file wins over the checkpoint's.
    other = ActionAdapter(4, 20)
    other.build()
    path = other.save(tmp_path / "other.json")
    assert make_env(GAME, model=ckpt, adapter=path).adapter.mapping == {0: 0, 1: 1, 2: 2, 3: 3}
    with pytest.raises(EnvError, match="maps 6 actions"):
        make_env(GAME, model=ckpt, adapter=ActionAdapter(6, 20))


def test_latent_action_mode_acts_through_the_inverse_adapter(tiny: FICCModel) -> None:
    adapter = ActionAdapter(4, 20)
    adapter.update([0, 1, 2, 3], [9, 4, 2, 13])
    adapter.build()
    env = make_env(GAME, model=tiny, adapter=adapter, latent_actions=True, seed=0)
    env.reset(seed=0)
    for code, real in ((9, 0), (4, 1), (13, 3), (0, 0)):
        assert env.step(code)[4]["real_action"] == real
    assert env.adapter.total == 8


def test_unusable_envs_are_refused_with_one_line(tiny: FICCModel) -> None:
    with pytest.raises(EnvError, match="not Discrete"):
        make_env(ImageEnv(continuous=True), model=tiny)
    small = FICCModel(FICCConfig.preset("tiny", num_codes=3))
    with pytest.raises(EnvError, match="allow_sharing"):
        make_env(GAME, model=small)
    shared = make_env(GAME, model=small, allow_sharing=True)
    assert sorted(set(shared.adapter.mapping.values())) == [0, 1, 2]
    with pytest.raises(EnvError, match="not an image"):
        make_env("CartPole-v1", model=tiny)
    with pytest.raises(EnvError, match="does not fit the model"):
        FICCWrapper(gym.make("CartPole-v1"), tiny)
    with pytest.raises(EnvError, match="does not take"):
        make_env(GAME, model=tiny, frobnicate=1)
    with pytest.raises(CheckpointError, match="unknown model"):
        make_env(GAME, model="no-such-model")


def test_image_envs_are_preprocessed_to_the_model(tiny: FICCModel) -> None:
    env = make_env(ImageEnv(render_mode="rgb_array"), model=tiny, frame_skip=1, seed=0)
    assert env.observation_space.shape == (32, 4, 4)
    run_checkers(env)
    pixels = preprocess_image_env(ImageEnv(), tiny.config.obs, frame_skip=1)
    obs, _ = pixels.reset(seed=0)
    assert obs.shape == (4, 64, 64) and obs.dtype == np.uint8
    # render() passes through to the raw env.
    env.reset(seed=0)
    assert env.render().shape == (48, 40, 3)  # type: ignore[union-attr]


def test_vector_wrapper_matches_single_and_skips_autoreset_steps(tiny_dir: Path) -> None:
    kw: dict[str, Any] = {"train": False, "noop_max": 0, "max_episode_steps": 12}
    venv = make_env(GAME, model=tiny_dir, num_envs=2, **kw)
    env = make_env(GAME, model=tiny_dir, **kw)
    assert isinstance(venv, FICCVectorWrapper)
    assert venv.single_observation_space == env.observation_space
    assert venv.observation_space.shape == (2, 32, 4, 4)
    vobs, _ = venv.reset(seed=0)
    sobs, _ = env.reset(seed=0)
    np.testing.assert_allclose(vobs[0], sobs, atol=1e-5)
    rng = np.random.default_rng(0)
    done = False
    skipped = 0
    for _ in range(16):
        actions = rng.integers(0, 4, size=2)
        vobs, _, vterm, vtrunc, vinfo = venv.step(actions)
        if done:
            # The vector sub-env resets on this step: no transition, nothing counted.
            assert vinfo["latent_action"][0] == -1 and not vinfo["_latent_action"][0]
            sobs, _ = env.reset()
            skipped += 1
        else:
            sobs, _, sterm, strunc, sinfo = env.step(int(actions[0]))
            assert vinfo["latent_action"][0] == sinfo["latent_action"]
            assert (vterm[0], vtrunc[0]) == (sterm, strunc)
        np.testing.assert_allclose(vobs[0], sobs, atol=1e-5)
        done = bool(vterm[0] or vtrunc[0])
    assert skipped == 1
    assert venv.adapter.total == 2 * 16 - 2  # one autoreset step per sub-env


def test_vector_wrapper_same_step_autoreset_uses_final_obs(tiny: FICCModel) -> None:
    obs_cfg = tiny.config.obs
    fns = [lambda: preprocess_image_env(ImageEnv(), obs_cfg, frame_skip=1)] * 2
    venv = SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    wrapped = FICCVectorWrapper(venv, tiny, include_pixels=True)
    assert wrapped.observation_space["latent"].shape == (2, 32, 4, 4)  # type: ignore[index]
    obs, _ = wrapped.reset(seed=0)
    for t in range(6):
        prev = obs
        obs, _, term, _, info = wrapped.step(np.array([t % 3, 1]))
        assert info["_latent_action"].all()
    assert term.all()
    # On the last step the transition ends in final_obs, not in the reset observation.
    with torch.inference_mode():
        final = np.stack(list(info["final_obs"]))
        s = tiny.encode(torch.from_numpy(prev["pixels"]))
        codes = tiny.infer_latent_action(s, tiny.encode(torch.from_numpy(final))).code.numpy()
    np.testing.assert_array_equal(info["latent_action"], codes)
    assert wrapped.adapter.total == 12


def test_vector_latent_action_mode_and_seeding(tiny_dir: Path) -> None:
    runs = []
    for _ in range(2):
        venv = make_env(GAME, model=tiny_dir, num_envs=2, latent_actions=True, seed=3)
        assert venv.single_action_space == spaces.Discrete(20)
        obs, _ = venv.reset(seed=3)
        seq = [obs]
        for codes in ([0, 1], [2, 3], [19, 5]):
            obs, _, _, _, info = venv.step(np.array(codes))
            seq.append(obs)
        np.testing.assert_array_equal(info["real_action"], venv.adapter.actions_for(np.array([19, 5])))
        runs.append(np.stack(seq))
        venv.close()
    np.testing.assert_array_equal(runs[0], runs[1])


def test_latent_action_inference_can_be_switched_off(tiny: FICCModel) -> None:
    env = make_env(GAME, model=tiny, infer_latent_actions=False, seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (32, 4, 4)
    info = env.step(1)[4]
    assert info["latent_action"] == -1
    assert env.adapter.total == 0
    venv = make_env(GAME, model=tiny, num_envs=2, infer_latent_actions=False, seed=0)
    venv.reset(seed=0)
    info = venv.step(np.array([0, 1]))[4]
    assert (info["latent_action"] == -1).all() and not info["_latent_action"].any()
    assert venv.adapter.total == 0
